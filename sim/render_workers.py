"""The simulated cameras' sensors in worker processes: frames rendered off the daemon's interpreter.

A frame is rendered by about sixty small numpy calls, each of which holds the interpreter lock. Eight camera threads
rendering in the daemon's own process take that lock from the pipeline, which no real camera does: a real camera's
frame lands in a buffer that its driver (Aravis's stream thread, the kernel's V4L2 DMA, depthai's device) filled
outside Python. With ``SimSpec.render_processes = N``, camera ``i`` is rendered by worker ``i mod N`` into a pool
of ``frame_buffers`` buffers in shared memory (one block for all of a worker's cameras), which the camera lends as
a driver lends its buffers: each request names the buffers that its frames still hold (:class:`~.render.Lending`),
into which the worker renders nothing.

Each worker builds the same world from the same spec, and computes the truth of an instant for its own cameras only
(:meth:`~mocapd.sim.world.SimWorld.truth`), so the frames are bit for bit those rendered in process. Each camera has
its own link to its worker, a ``SOCK_SEQPACKET`` socket pair, on which a frame costs one fixed-size message each way
(:data:`REQUEST`, :data:`REPLY`: a quarter of the CPU time of pickled :class:`~multiprocessing.connection.Connection`
messages, on either side). A worker renders the requests waiting for it in one batch
(:meth:`~mocapd.sim.world.SimWorld.render_many`).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import mmap
import os
import selectors
import socket
import struct
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

import numpy as np

from mocapd.daemon.core import realtime, worker
from mocapd.daemon.core.errors import DeviceError

from .render import Lending

if TYPE_CHECKING:
    from .world import RenderRequest, SimWorld

log = logging.getLogger(__name__)

REQUEST = struct.Struct("<dddQ")
"""A camera's request, one message: ``t_s`` (s), ``exposure_us``, ``gain_db`` and the buffers of its pool that its
frames hold (bit i: buffer i)."""
REPLY = struct.Struct("<iq")
"""The worker's reply, one message: the index of the buffer rendered and when it was painted (host
``time.monotonic_ns``), or −1 and 0 followed by the UTF-8 text of the worker's error (the whole message at most
:data:`MAX_REPLY` bytes)."""
MAX_REPLY = 4096


class RenderWorkers:
    """``spec.render_processes`` worker processes rendering the frames of a world of ``spec`` (a
    :class:`~mocapd.sim.world.SimSpec` with ``frame_buffers`` ≥ 2), for ``cameras`` cameras. Each camera has its
    own link to its worker, so a worker that gets its turn on a core renders every camera waiting on it in one batch,
    and no camera waits for another's reply. :meth:`expose` is for one thread per camera; :meth:`close` stops the
    workers and frees the shared memory. The workers run under ``SCHED_IDLE`` with ``idle``, at nice 10
    otherwise (:func:`mocapd.daemon.core.realtime.background`), whatever the scheduling of the thread that starts
    them."""

    def __init__(self, spec, cameras: int, *, idle: bool = False):
        w, h = spec.rig.resolution
        n = spec.render_processes
        shape = (spec.frame_buffers, h, w)
        self._files = [os.memfd_create(f"mocapd-sim-render-worker-{k}") for k in range(n)]
        for k, fd in enumerate(self._files):  # the pools of worker k's cameras, in one block
            os.ftruncate(fd, max(len(range(k, cameras, n)), 1) * int(np.prod(shape)))
        blocks = [np.frombuffer(mmap.mmap(fd, 0), np.uint8).reshape(-1, *shape) for fd in self._files]
        self._buffers = [blocks[i % n][i // n] for i in range(cameras)]
        self.lending = [Lending(spec.frame_buffers) for _ in range(cameras)]
        """Camera index → how its pool is lent (``latest``: the buffer of the frame it was given last)."""
        self.painted_ns = [0] * cameras
        """Camera index → when the frame it was given last was painted (host ``time.monotonic_ns``)."""
        serial = dataclasses.replace(spec, render_processes=0)
        self._links: list[socket.socket | None] = [None] * cameras
        self._replies = [bytearray(MAX_REPLY) for _ in range(cameras)]
        self._control: list[Connection] = []
        self._processes = []
        try:
            for k in range(n):
                mine, theirs = {}, {}
                for i in range(k, cameras, n):
                    mine[i], theirs[i] = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                cameras_of_k = {i: (i // n, link.fileno()) for i, link in theirs.items()}
                links_of_k = [link.fileno() for link in theirs.values()]
                process, control = worker.spawn(__name__, inherit=[self._files[k], *links_of_k])
                for link in theirs.values():
                    link.close()
                self._processes.append(process)
                self._control.append(control)
                for i, link in mine.items():
                    self._links[i] = link
                control.send((serial, self._files[k], cameras_of_k, idle))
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
            self._links[camera].send(REQUEST.pack(t_s, exposure_us, gain_db, held))
        except OSError as e:
            raise DeviceError(f"sim: render worker {camera % len(self._control)} has gone ({e})") from e
        return functools.partial(self._frame, camera)

    def _frame(self, camera: int) -> np.ndarray:
        if not self._control:
            raise DeviceError("sim: the render workers are closed")
        k, link, reply = camera % len(self._control), self._links[camera], self._replies[camera]
        try:
            size = link.recv_into(reply)
        except OSError as e:
            raise DeviceError(f"sim: render worker {k} has gone ({e})") from e
        if size == 0:
            raise DeviceError(f"sim: render worker {k} has gone (its end of the link closed)")
        index, painted_ns = REPLY.unpack_from(reply)
        if index < 0:
            raise DeviceError(f"sim: render worker {k}: {reply[REPLY.size : size].decode(errors='replace')}")
        self.lending[camera].latest, self.painted_ns[camera] = index, painted_ns
        frame = self._buffers[camera][index].view()
        frame.flags.writeable = False
        return frame

    def close(self) -> None:
        for link in self._links:
            if link is not None:
                link.close()
        for process, control in zip(self._processes, self._control):
            worker.stop(process, control)
        self._control, self._links, self._processes = [], [], []
        self._buffers = []  # the mappings go with the last frame a consumer holds
        for fd in self._files:
            os.close(fd)
        self._files = []


def _serve(control: Connection) -> None:
    """A worker: given ``(spec, memory, cameras, idle)`` first (the inherited file descriptor of the shared memory of
    its cameras' pools, camera index → its pool's place in that memory and the inherited file descriptor of its
    link, and whether to run under ``SCHED_IDLE``), the world of ``spec``, rendering each camera's frames into its
    buffers as its link asks, until told to stop (None) or the control link closes. The requests waiting when it
    wakes are rendered in one batch (:meth:`~mocapd.sim.world.SimWorld.render_many`), with those that came while it
    prepared their instant (its truth, its spots): the cameras exposed on one pulse ask for their frames within a
    millisecond or so."""
    from .world import RenderRequest, SimWorld

    spec, memory, cameras, idle = control.recv()
    (realtime.idle if idle else realtime.background)()  # the cameras' electronics, not the daemon's frame path

    def make() -> tuple[SimWorld, dict[socket.socket, int]]:
        w, h = spec.rig.resolution
        block = np.frombuffer(mmap.mmap(memory, 0), np.uint8).reshape(-1, spec.frame_buffers, h, w)
        buffers = {i: block[place] for i, (place, _) in cameras.items()}  # one block: painted together
        return SimWorld(spec, buffers=buffers), {socket.socket(fileno=fd): i for i, (_, fd) in cameras.items()}

    world, links = worker.set_up(control, make) or (None, {})
    message = bytearray(REQUEST.size + 1)  # a longer message shows as one, and is answered as wrong

    def drop(link: socket.socket) -> None:  # the camera's end has closed
        selector.unregister(link)
        del links[link]
        link.close()

    def receive(events, batch: dict[socket.socket, RenderRequest | Exception]) -> bool:
        """Add the requests of the links among ``events`` to ``batch`` (one per link); False: stop."""
        for key, _ in events:
            if key.fileobj is control:
                try:
                    if control.recv() is None:
                        return False
                except (EOFError, OSError):
                    return False
            elif key.fileobj not in batch:
                link = key.fileobj
                try:
                    size = link.recv_into(message)
                except OSError:
                    size = 0
                if not size:
                    drop(link)
                    continue
                try:
                    t_s, exposure_us, gain_db, held = REQUEST.unpack(message[:size])
                except struct.error as e:
                    batch[link] = e
                    continue
                batch[link] = RenderRequest(key.data, t_s, exposure_us, gain_db)
                world.pools[key.data].lending.held = {i for i in range(spec.frame_buffers) if held >> i & 1}
        return True

    with selectors.DefaultSelector() as selector:
        selector.register(control, selectors.EVENT_READ)
        for link, camera in links.items():
            selector.register(link, selectors.EVENT_READ, camera)
        while links:
            batch: dict[socket.socket, RenderRequest | Exception] = {}
            if not receive(selector.select(), batch):
                return
            if not batch:
                continue
            for t_s in {r.t_s for r in batch.values() if isinstance(r, RenderRequest)}:
                try:
                    world.prepare(t_s)  # cached for render_many; meanwhile more requests come
                except Exception:  # answered by render_many, which meets it again
                    pass
            if not receive(selector.select(0), batch):
                return
            for link, reply in zip(list(batch), _answer(world, list(batch.values()))):
                try:
                    link.send(reply)
                except OSError:
                    drop(link)


def _answer(world: SimWorld, requests: list[RenderRequest | Exception]) -> list[bytes]:
    """The :data:`REPLY` to each request of ``requests`` (one per camera; an error: a message that was not a
    :data:`REQUEST`), once their frames are rendered together. A request that fails is answered with its error,
    and the others as if it had not come."""
    valid = [r for r in requests if not isinstance(r, Exception)]
    try:
        frames = iter(world.render_many(valid))
    except Exception as e:  # painting them together failed: none is rendered
        frames = iter([e] * len(valid))
    painted_ns = time.monotonic_ns()
    replies = []
    for r in requests:
        result = r if isinstance(r, Exception) else next(frames)
        if isinstance(result, Exception):
            replies.append((REPLY.pack(-1, 0) + f"{type(result).__name__}: {result}".encode())[:MAX_REPLY])
        else:
            replies.append(REPLY.pack(world.pools[r.camera].lending.latest, painted_ns))
    return replies


if __name__ == "__main__":
    _serve(worker.parent_link())
