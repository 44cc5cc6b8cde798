"""The simulated cameras' sensors in worker processes: frames rendered off the daemon's interpreter.

A frame is rendered by about sixty small numpy calls, each of which holds the interpreter lock. Eight camera threads
rendering in the daemon's own process take that lock from the pipeline, which no real camera does: a real camera's
frame lands in a buffer that its driver (Aravis's stream thread, the kernel's V4L2 DMA, depthai's device) filled
outside Python. With ``SimSpec.render_processes = N``, camera ``i`` is rendered by worker ``i mod N`` into a pool
of ``frame_buffers`` buffers in shared memory, which the camera hands out as a driver hands out its buffers: a frame
is valid until ``frame_buffers`` more of its camera's have been rendered.

Each worker builds the same world from the same spec (the truth of an instant is computed in each worker that renders
it), so the frames are bit for bit those rendered in process. A request is ``(camera, t_s, exposure_us, gain_db)``,
the reply the index of the buffer rendered, or the text of the worker's error.
"""

from __future__ import annotations

import dataclasses
import logging
import mmap
import os
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection

import numpy as np

from mocapd.daemon.errors import DeviceError

log = logging.getLogger(__name__)

START_TIMEOUT_S = 60.0
"""A worker starts a fresh interpreter and imports numpy, OpenCV and SciPy: on a busy 2-core machine, seconds."""


class RenderWorkers:
    """``spec.render_processes`` worker processes rendering the frames of a world of ``spec`` (a
    :class:`~mocapd.sim.world.SimSpec` with ``frame_buffers`` ≥ 1). :meth:`render` is safe from many threads;
    :meth:`close` stops the workers and frees the shared memory."""

    def __init__(self, spec, cameras: int):
        w, h = spec.rig.resolution
        n = spec.render_processes
        shape = (spec.frame_buffers, h, w)
        self._files = [os.memfd_create(f"mocapd-sim-camera-{i}") for i in range(cameras)]
        for fd in self._files:
            os.ftruncate(fd, int(np.prod(shape)))
        self._buffers = [np.frombuffer(mmap.mmap(fd, 0), np.uint8).reshape(shape) for fd in self._files]
        serial = dataclasses.replace(spec, render_processes=0)
        self._links: list[Connection] = []
        self._locks = [threading.Lock() for _ in range(n)]
        self._processes: list[subprocess.Popen] = []
        try:
            for k in range(n):
                mine, theirs = socket.socketpair()
                files = {i: self._files[i] for i in range(k, cameras, n)}
                self._processes.append(subprocess.Popen(
                    [sys.executable, "-m", __name__, str(theirs.fileno())], pass_fds=[theirs.fileno(), *files.values()]))
                theirs.close()
                self._links.append(Connection(mine.detach()))
                self._links[-1].send((serial, files))
            for k, link in enumerate(self._links):
                try:
                    if not link.poll(START_TIMEOUT_S):
                        raise DeviceError(f"sim: render worker {k} did not start within {START_TIMEOUT_S:.0f} s")
                    reply = link.recv()
                except (EOFError, OSError) as e:
                    raise DeviceError(f"sim: render worker {k} exited while starting") from e
                if reply != "ready":
                    raise DeviceError(f"sim: render worker {k} failed to start: {reply}")
        except BaseException:
            self.close()
            raise
        log.info("sim: %d cameras rendered by %d worker processes", cameras, n)

    def render(self, camera: int, t_s: float, *, exposure_us: float, gain_db: float) -> np.ndarray:
        """Camera ``camera``'s ``(h, w)`` uint8 frame at ``t_s``: a read-only view of its buffer in shared memory.
        DeviceError when its worker has gone."""
        k = camera % len(self._links)
        try:
            with self._locks[k]:                  # one request at a time on a worker's pipe (the GIL is free meanwhile)
                self._links[k].send((camera, t_s, exposure_us, gain_db))
                reply = self._links[k].recv()
        except (EOFError, OSError) as e:
            raise DeviceError(f"sim: render worker {k} has gone ({e or type(e).__name__})") from e
        if isinstance(reply, str):
            raise DeviceError(f"sim: render worker {k}: {reply}")
        frame = self._buffers[camera][reply].view()
        frame.flags.writeable = False
        return frame

    def close(self) -> None:
        for link in self._links:
            try:
                link.send(None)
            except OSError:
                pass
            link.close()
        for process in self._processes:
            try:
                process.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self._links, self._processes = [], []
        self._buffers = []                          # the mappings go with the last frame a consumer holds
        for fd in self._files:
            os.close(fd)
        self._files = []


def _serve(link: Connection) -> None:
    """A worker: given ``(spec, files)`` first, the world of ``spec``, rendering the cameras of ``files`` (camera
    index → the file descriptor of its buffers' shared memory, inherited) into them until told to stop (None) or
    the link closes."""
    from .render import FramePool
    from .world import SimWorld

    spec, files = link.recv()
    try:
        world = SimWorld(spec)
        w, h = spec.rig.resolution
        for i, fd in files.items():
            buffers = np.frombuffer(mmap.mmap(fd, 0), np.uint8).reshape(spec.frame_buffers, h, w)
            world.pools[i] = FramePool(world.renderers[i], spec.frame_buffers, buffers=buffers)
    except Exception as e:                          # the parent says which worker and why
        link.send(f"{type(e).__name__}: {e}")
        return
    link.send("ready")
    while True:
        try:
            request = link.recv()
        except (EOFError, OSError):
            break
        if request is None:
            break
        camera, t_s, exposure_us, gain_db = request
        try:
            world.render(camera, t_s, exposure_us=exposure_us, gain_db=gain_db)
            link.send(world.pools[camera].latest)
        except Exception as e:                      # a request that fails is answered, and the worker goes on
            link.send(f"{type(e).__name__}: {e}")


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])))
