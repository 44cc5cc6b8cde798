"""The simulated cameras' sensors in worker processes: frames rendered off the daemon's interpreter.

A frame is rendered by about sixty small numpy calls, each of which holds the interpreter lock. Eight camera threads
rendering in the daemon's own process take that lock from the pipeline, which no real camera does: a real camera's
frame lands in a buffer that its driver (Aravis's stream thread, the kernel's V4L2 DMA, depthai's device) filled
outside Python. With ``SimSpec.render_processes = N``, camera ``i`` is rendered by worker ``i mod N`` into a pool
of ``frame_buffers`` buffers in shared memory, which the camera hands out as a driver hands out its buffers: a frame
is valid until ``frame_buffers`` more of its camera's have been rendered.

Each worker builds the same world from the same spec (the truth of an instant is computed in each worker that renders
it), so the frames are bit for bit those rendered in process. A request is ``(t_s, exposure_us, gain_db)``,
sent on the camera's own link, the reply the index of the buffer rendered, or the text of the worker's error.
"""

from __future__ import annotations

import dataclasses
import logging
import mmap
import os
import socket
from multiprocessing.connection import Connection, wait

import numpy as np

from mocapd.daemon import worker
from mocapd.daemon.errors import DeviceError

log = logging.getLogger(__name__)


class RenderWorkers:
    """``spec.render_processes`` worker processes rendering the frames of a world of ``spec`` (a
    :class:`~mocapd.sim.world.SimSpec` with ``frame_buffers`` ≥ 1), for ``cameras`` cameras. Each camera has its
    own link to its worker, so a worker that gets its turn on a core renders every camera waiting on it back to back,
    and no camera waits for another's reply. :meth:`render` is for one thread per camera; :meth:`close` stops the
    workers and frees the shared memory."""

    def __init__(self, spec, cameras: int):
        w, h = spec.rig.resolution
        n = spec.render_processes
        shape = (spec.frame_buffers, h, w)
        self._files = [os.memfd_create(f"mocapd-sim-camera-{i}") for i in range(cameras)]
        for fd in self._files:
            os.ftruncate(fd, int(np.prod(shape)))
        self._buffers = [np.frombuffer(mmap.mmap(fd, 0), np.uint8).reshape(shape) for fd in self._files]
        serial = dataclasses.replace(spec, render_processes=0)
        self._links: list[Connection | None] = [None] * cameras
        self._control: list[Connection] = []
        self._processes = []
        try:
            for k in range(n):
                mine, theirs = {}, {}
                for i in range(k, cameras, n):
                    mine[i], theirs[i] = socket.socketpair()
                cameras_of_k = {i: (self._files[i], link.fileno()) for i, link in theirs.items()}
                process, control = worker.spawn(__name__, inherit=[fd for pair in cameras_of_k.values() for fd in pair])
                for link in theirs.values():
                    link.close()
                self._processes.append(process)
                self._control.append(control)
                for i, link in mine.items():
                    self._links[i] = Connection(link.detach())
                control.send((serial, cameras_of_k))
            for k, control in enumerate(self._control):
                worker.started(control, f"sim: render worker {k}")
        except BaseException:
            self.close()
            raise
        log.info("sim: %d cameras rendered by %d worker processes", cameras, n)

    def render(self, camera: int, t_s: float, *, exposure_us: float, gain_db: float) -> np.ndarray:
        """Camera ``camera``'s ``(h, w)`` uint8 frame at ``t_s``: a read-only view of its buffer in shared memory
        (the interpreter lock is free while the worker renders). DeviceError when its worker has gone."""
        k = camera % len(self._control)
        try:
            self._links[camera].send((t_s, exposure_us, gain_db))
            reply = self._links[camera].recv()
        except (EOFError, OSError) as e:
            raise DeviceError(f"sim: render worker {k} has gone ({e or type(e).__name__})") from e
        if isinstance(reply, str):
            raise DeviceError(f"sim: render worker {k}: {reply}")
        frame = self._buffers[camera][reply].view()
        frame.flags.writeable = False
        return frame

    def close(self) -> None:
        for link in self._links:
            if link is not None:
                link.close()
        for process, control in zip(self._processes, self._control):
            worker.stop(process, control)
        self._control, self._links, self._processes = [], [], []
        self._buffers = []                          # the mappings go with the last frame a consumer holds
        for fd in self._files:
            os.close(fd)
        self._files = []


def _serve(control: Connection) -> None:
    """A worker: given ``(spec, cameras)`` first (camera index → the inherited file descriptors of its buffers'
    shared memory and of its link), the world of ``spec``, rendering each camera's frames into its buffers as its
    link asks, until told to stop (None) or the control link closes."""
    from .render import FramePool
    from .world import SimWorld

    spec, cameras = control.recv()

    def make() -> tuple[SimWorld, dict[Connection, int]]:
        world, (w, h) = SimWorld(spec), spec.rig.resolution
        for i, (buffers_fd, _) in cameras.items():
            buffers = np.frombuffer(mmap.mmap(buffers_fd, 0), np.uint8).reshape(spec.frame_buffers, h, w)
            world.pools[i] = FramePool(world.renderers[i], spec.frame_buffers, buffers=buffers)
        return world, {Connection(link_fd): i for i, (_, link_fd) in cameras.items()}

    world, links = worker.set_up(control, make) or (None, {})
    while links:
        for link in wait([control, *links]):
            if link is control:
                try:
                    if control.recv() is None:
                        return
                except (EOFError, OSError):
                    return
                continue
            camera = links[link]
            try:
                t_s, exposure_us, gain_db = link.recv()
            except (EOFError, OSError):
                del links[link]
                continue
            try:
                world.render(camera, t_s, exposure_us=exposure_us, gain_db=gain_db)
                link.send(world.pools[camera].latest)
            except Exception as e:                  # a request that fails is answered, and the worker goes on
                link.send(f"{type(e).__name__}: {e}")


if __name__ == "__main__":
    _serve(worker.parent_link())
