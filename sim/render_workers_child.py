"""A render worker's program (``python -m mocapd.sim.render_workers_child FD``, started by
:class:`~mocapd.sim.render_workers.RenderWorkers`): the world of the spec it is sent, rendering its cameras' frames
into their buffers in shared memory as their links ask (the messages of :data:`~mocapd.sim.render_workers.RENDER`).
"""

from __future__ import annotations

import collections
import mmap
import selectors
import socket
import time

import numpy as np

from mocapd.daemon.core import link, realtime, worker

from .render_workers import MAX_MESSAGE, RENDER, RenderAsk, Rendered, RenderSetup, Sensed, failed
from .spec import RenderRequest
from .world import SimWorld


def _schedule(setup: RenderSetup) -> None:
    """Schedule this worker as :class:`~mocapd.sim.render_workers.RenderWorkers` says: rendering, under
    ``SCHED_IDLE`` beside a real-time frame path and at nice 10 otherwise; computing centroids, at normal priority."""
    if setup.spec.centroids_only:
        realtime.normal()
    else:
        (realtime.idle if setup.beside_realtime else realtime.background)()


def _serve(control: link.Link) -> None:
    """A worker: given a :class:`~mocapd.sim.render_workers.RenderSetup` first, the world of its spec, rendering
    each camera's frames into its buffers as its link asks, until told to stop (:class:`~mocapd.daemon.core.link.Stop`)
    or the control link closes. The requests waiting when it wakes are rendered in one batch
    (:meth:`~mocapd.sim.world.SimWorld.render_many`), with those that came while it prepared their instant (its
    truth, its spots): the cameras exposed on one pulse ask for their frames within a millisecond or so. A message
    on a camera's link that is not a :class:`~mocapd.sim.render_workers.RenderAsk` is answered with its error."""

    def make(setup: RenderSetup) -> tuple[RenderSetup, SimWorld, dict[socket.socket, int]]:
        _schedule(setup)  # the cameras' electronics, not the frame path
        spec = setup.spec
        if setup.memory is None:  # centroids_only: nothing rendered
            buffers = dict.fromkeys(setup.cameras)
        else:
            w, h = spec.rig.resolution
            block = np.frombuffer(mmap.mmap(setup.memory, 0), np.uint8).reshape(-1, spec.frame_buffers, h, w)
            buffers = {i: block[place] for i, (place, _) in setup.cameras.items()}  # one block: painted together
        links = {socket.socket(fileno=fd): i for i, (_, fd) in setup.cameras.items()}
        return setup, SimWorld(spec, buffers=buffers), links

    made = worker.set_up(control, RenderSetup, make)
    if made is None:
        return
    setup, world, links = made
    message = bytearray(MAX_MESSAGE)

    outbox: dict[socket.socket, collections.deque[bytes]] = {end: collections.deque() for end in links}
    """Each link's answers that its socket had no room for yet, oldest first."""

    def drop(end: socket.socket) -> None:  # the camera's end has closed
        selector.unregister(end)
        del links[end], outbox[end]
        end.close()

    def flush(end: socket.socket) -> None:
        """Send the link's waiting answers, as many as its socket takes; the link is watched for room while some
        are left, so that a camera that does not read holds up none of the others."""
        waiting = outbox[end]
        was_full = selector.get_key(end).events & selectors.EVENT_WRITE
        try:
            while waiting:
                end.send(waiting[0], socket.MSG_DONTWAIT)
                waiting.popleft()
        except BlockingIOError:
            pass
        except OSError:
            drop(end)
            return
        if bool(waiting) != bool(was_full):
            selector.modify(end, selectors.EVENT_READ | (selectors.EVENT_WRITE if waiting else 0), links[end])

    def receive(events, batch: dict[socket.socket, RenderRequest | Exception]) -> bool:
        """Add the requests of the links among ``events`` to ``batch`` (one per link), and send the answers of those
        with room for them again; False: stop."""
        for key, mask in events:
            if mask & selectors.EVENT_WRITE and key.fileobj in outbox:
                flush(key.fileobj)
            if not mask & selectors.EVENT_READ or key.fileobj not in links and key.fileobj is not control:
                continue
            if key.fileobj is control:
                try:
                    if isinstance(control.recv(), link.Stop):
                        return False
                except (EOFError, OSError):
                    return False
                except link.LinkError:  # not for a camera: nothing to answer
                    pass
            elif key.fileobj not in batch:
                end = key.fileobj
                try:
                    size = end.recv_into(message)
                except OSError:
                    size = 0
                if not size:
                    drop(end)
                    continue
                try:
                    ask = RENDER.decode(memoryview(message)[:size])
                    if not isinstance(ask, RenderAsk):
                        raise link.LinkError(f"{RENDER.name}: a {type(ask).__name__} is not a request")
                except link.LinkError as e:
                    batch[end] = e
                    continue
                batch[end] = RenderRequest(key.data, ask.t_s, ask.exposure_us, ask.gain_db)
                if world.pools is not None:
                    lending = world.pools[key.data].lending
                    lending.held = {i for i in range(setup.spec.frame_buffers) if ask.held >> i & 1}
        return True

    with selectors.DefaultSelector() as selector:
        selector.register(control, selectors.EVENT_READ)
        for end, camera in links.items():
            selector.register(end, selectors.EVENT_READ, camera)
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
            for end, reply in zip(list(batch), _answer(world, list(batch.values()))):
                if end in outbox:  # (not closed meanwhile)
                    outbox[end].append(reply if isinstance(reply, bytes) else RENDER.encode(reply))
                    flush(end)


def _answer(world: SimWorld, requests: list[RenderRequest | Exception]) -> list[Rendered | bytes]:
    """The reply to each request of ``requests`` (one per camera; an error: a message that was not a request), once
    their frames are rendered together: its :class:`~mocapd.sim.render_workers.Rendered` (with ``centroids_only``,
    its encoded :class:`~mocapd.sim.render_workers.Sensed`), or the encoded
    :class:`~mocapd.sim.render_workers.RenderFailed` of its error (:func:`~mocapd.sim.render_workers.failed`). A
    request that fails is answered with its error, and the others as if it had not come."""
    if world.spec.centroids_only:
        return [r if isinstance(r, Exception) else _sensed(world, r) for r in requests]
    valid = [r for r in requests if not isinstance(r, Exception)]
    try:
        frames = iter(world.render_many(valid))
    except Exception as e:  # painting them together failed: none is rendered
        frames = iter([e] * len(valid))
    painted_ns = time.monotonic_ns()
    replies: list[Rendered | bytes] = []
    for r in requests:
        result = r if isinstance(r, Exception) else next(frames)
        if isinstance(result, Exception):
            replies.append(failed(result))
        else:
            replies.append(Rendered(world.pools[r.camera].lending.latest, painted_ns))
    return replies


def _sensed(world: SimWorld, r: RenderRequest) -> bytes:
    """The encoded :class:`~mocapd.sim.render_workers.Sensed` of request ``r``'s centroids, or the
    :class:`~mocapd.sim.render_workers.RenderFailed` of its error, or of more of them than a message holds."""
    try:
        found = world.centroids(r.camera, r.t_s)
        reply = RENDER.encode(Sensed(time.monotonic_ns(), *found))
    except Exception as e:
        return failed(e)
    if len(reply) > MAX_MESSAGE:
        return failed(f"camera {r.camera} sees {len(found[0])} centroids at {r.t_s} s, more than a message holds")
    return reply


if __name__ == "__main__":
    _serve(worker.parent_link(RENDER))
