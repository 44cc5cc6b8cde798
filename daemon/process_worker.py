"""The processing stage and the publisher in a process of their own: :class:`ProcessWorker` offers the calls of
:class:`~mocapd.daemon.process.Processor` that the runtime makes, and a worker process (:mod:`.worker`) runs the
Processor itself, makes the frame set's messages and publishes them on the PUB socket
(:class:`~mocapd.daemon.publish.Publisher`), which it binds.

Why: processing a frame set is about 1.4 ms of Python and small numpy calls (``bench/bench_process.py``). In the
daemon's process it shares one interpreter lock with eight camera threads, the trigger's threads and the assembler,
each waking hundreds of times a second; on this 2-core machine at 100 Hz that left it a tenth of a core, 19 frame
sets a second, while the same work (then 2.7 ms) in a process of its own, on the same loaded machine, took 3.7 ms a
set. Only frame sets (centroids) go to the worker: pixels never leave the camera threads. The messages go out from
where they are made: handing them back to the daemon's processing thread to publish cost 1.2 ms of the latency
(median, at 50 Hz), the time that thread took to get the interpreter lock back from the camera threads. The daemon's
own messages (``status``, ``description``, ``calibration``) go to the worker to be published; the worker re-sends
the description when due.

Each call sends its arguments and waits for the answer (the daemon's interpreter lock is free meanwhile); an error
raised by the stage comes back and is raised again; a worker that has gone is :class:`~mocapd.daemon.worker.WorkerLost`.
Frame sets cross the link packed (:func:`pack`, :func:`unpack`), each field of the centroids as one array over all
cameras: eight cameras' frame set is packed and pickled in 0.035 ms instead of 0.09 (eight Centroids of six arrays
each), and unpickled and unpacked in 0.035 ms instead of 0.06. One thread makes the calls.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from . import log as logs
from . import messages, worker
from .assemble import CameraSyncStats, FrameSet
from .calibration.calfile import Calibration
from .config import PublishConfig
from .detect import Centroids
from .errors import MocapError
from .model.markerset import MarkerSet
from .model.subject import Subject
from .process import Processor, messages_of
from .publish import Publisher

NAME = "the processing worker"


@dataclasses.dataclass(frozen=True)
class Published:
    """The worker's publisher's counters (:class:`~mocapd.daemon.publish.Publisher`)."""
    sent: int = 0
    dropped: int = 0


class ProcessWorker:
    """A :class:`~mocapd.daemon.process.Processor` of ``calibration``, ``markerset``, ``subject`` and
    ``min_markers``, and a :class:`~mocapd.daemon.publish.Publisher` bound as ``publish`` says, in a worker process.
    :attr:`subject`, :attr:`labelled` and :attr:`static_missing` mirror the worker's, :attr:`published` its
    publisher's counters as of the last call. :attr:`endpoint` is the PUB socket's. :attr:`cpu_us` is the worker's
    CPU time spent on the calls so far (µs). A binding that fails is the ConfigError of
    :func:`~mocapd.daemon.sockets.bind`. :meth:`close` stops the worker (and closes the socket)."""

    def __init__(self, calibration: Calibration, markerset: MarkerSet, *, subject: Subject | None = None,
                 min_markers: int = 3, publish: PublishConfig):
        self._process, self._link = worker.spawn(__name__)
        self.cpu_us = 0
        self.published = Published()
        try:
            self._link.send((calibration, markerset, subject, min_markers, publish,
                             logging.getLevelName(logging.getLogger().getEffectiveLevel())))
            worker.started(self._link, NAME)
            self.endpoint: str = self._call("endpoint")
        except BaseException:
            self.close()
            raise
        self.subject = subject
        self.labelled = False
        self.static_missing: tuple[str, ...] = ()
        """The markers the last static labelling did not find."""

    def messages(self, frame_set: FrameSet, counters: Mapping[str, CameraSyncStats], *, mode: str,
                 recording: bool) -> list[list[bytes]]:
        """Process ``frame_set`` and publish its messages (:func:`~mocapd.daemon.process.messages_of`); those
        messages, for the recorder."""
        return self._call("messages", pack(frame_set), counters, mode, recording)

    def publish(self, message: list[bytes]) -> None:
        """Publish one of the daemon's own messages (``[topic, json]``)."""
        self._call("publish", message)

    def describe(self, description: messages.Description) -> None:
        """Set the description the worker publishes (:meth:`~mocapd.daemon.publish.Publisher.describe`)."""
        self._call("describe", description)

    def start(self, frame_sets: Sequence[FrameSet], *, calibrate: bool, static: str = "") -> Subject:
        """As :meth:`Processor.start`."""
        self.subject, self.static_missing = self._call("start", [pack(fs) for fs in frame_sets], calibrate, static)
        self.labelled = True
        return self.subject

    def replace(self, *, calibration: Calibration | None = None, subject: Subject | None = None) -> None:
        """As :meth:`Processor.replace`."""
        self._call("replace", calibration, subject)
        if subject is not None:
            self.subject = subject

    def close(self) -> None:
        if self._link is not None:
            worker.stop(self._process, self._link)
            self._link = None

    def _call(self, request: str, *args: Any) -> Any:
        if self._link is None:
            raise worker.WorkerLost(f"{NAME} was stopped")
        try:
            self._link.send((request, args))
            ok, value, cpu_us, published = self._link.recv()
        except (EOFError, OSError) as e:
            raise worker.WorkerLost(f"{NAME} has gone ({e or type(e).__name__})") from e
        self.cpu_us += cpu_us
        self.published = Published(*published)
        if not ok:
            raise value
        return value


_FIELDS = tuple(f.name for f in dataclasses.fields(Centroids))
_SCALARS, _ARRAYS = _FIELDS[:_FIELDS.index("uv_px")], _FIELDS[_FIELDS.index("uv_px"):]
"""A :class:`~mocapd.daemon.detect.Centroids` lists the frame's identity and timing first, then its arrays, from
``uv_px`` on: :func:`pack` sends each array field as one array over the cameras."""
_HEADER = tuple(f.name for f in dataclasses.fields(FrameSet) if f.name != "centroids")


def pack(frame_set: FrameSet) -> tuple:
    """``frame_set`` as plain values for the link: its own fields but the centroids; whether each camera is present
    (bool per camera); per present camera, its centroids' other fields (:data:`_SCALARS`) and count; and per array
    field (:data:`_ARRAYS`), the present cameras' arrays end to end. :func:`unpack` makes the frame set again."""
    members = [c for c in frame_set.centroids if c is not None]
    return (tuple(getattr(frame_set, name) for name in _HEADER),
            tuple(c is not None for c in frame_set.centroids),
            tuple(tuple(getattr(c, name) for name in _SCALARS) for c in members),
            tuple(len(c) for c in members),
            tuple(np.concatenate([getattr(c, name) for c in members]) for name in _ARRAYS) if members else ())


def unpack(packed: tuple) -> FrameSet:
    """The frame set of :func:`pack`, with the same values; each camera's arrays are views into the packed ones."""
    header, present, scalars, counts, arrays = packed
    ends = list(itertools.accumulate(counts))
    members = iter([Centroids(*values, *[a[end - n:end] for a in arrays])
                    for values, n, end in zip(scalars, counts, ends)])
    return FrameSet(**dict(zip(_HEADER, header)), centroids=tuple(next(members) if p else None for p in present))


def _messages(processor: Processor, publisher: Publisher, frame_set: tuple,
              counters: Mapping[str, CameraSyncStats], mode: str, recording: bool) -> list[list[bytes]]:
    made = []
    for message in messages_of(processor.process(unpack(frame_set)), counters, mode=mode, recording=recording):
        publisher.publish(message)
        made.append(message)
    processor.predict()
    return made


def _start(processor: Processor, publisher: Publisher, frame_sets: Sequence[tuple], calibrate: bool, static: str
           ) -> tuple[Subject, tuple[str, ...]]:
    subject = processor.start([unpack(fs) for fs in frame_sets], calibrate=calibrate, static=static)
    return subject, tuple(processor.pipeline.static_labels.missing)


def _replace(processor: Processor, publisher: Publisher, calibration: Calibration | None,
             subject: Subject | None) -> None:
    processor.replace(calibration=calibration, subject=subject)


def _publish(processor: Processor, publisher: Publisher, message: list[bytes]) -> None:
    publisher.publish(message)


def _describe(processor: Processor, publisher: Publisher, description: messages.Description) -> None:
    publisher.describe(description, now_s=time.monotonic())


def _endpoint(processor: Processor, publisher: Publisher) -> str:
    return publisher.endpoint


REQUESTS = {"messages": _messages, "start": _start, "replace": _replace, "publish": _publish,
            "describe": _describe, "endpoint": _endpoint}


def _serve(link) -> None:
    """The worker: a Processor and a Publisher of what the first message gives (with the daemon's log level),
    answering ``(request, args)`` with ``(ok, value, cpu_us, (sent, dropped))`` until told to stop (None) or the link
    closes; between requests, the description is re-sent when due."""
    calibration, markerset, subject, min_markers, publish, level = link.recv()
    logs.configure(level)
    made = worker.set_up(link, lambda: (Processor(calibration, markerset, subject=subject, min_markers=min_markers),
                                        Publisher(publish)))
    if made is None:
        return
    processor, publisher = made
    try:
        while True:
            try:
                request = link.recv() if link.poll(publish.description_interval_s) else ()
            except (EOFError, OSError):
                return
            if request is None:
                return
            if request:
                _answer(link, processor, publisher, *request)
            publisher.tick(now_s=time.monotonic())
    finally:
        publisher.close()


def _answer(link, processor: Processor, publisher: Publisher, name: str, args: tuple) -> None:
    started_ns = time.thread_time_ns()
    try:
        reply = (True, REQUESTS[name](processor, publisher, *args))
    except MocapError as e:
        reply = (False, e)
    except Exception as e:                          # the daemon counts it and goes on; it may not unpickle, so text
        reply = (False, RuntimeError(f"{type(e).__name__}: {e}"))
    link.send((*reply, (time.thread_time_ns() - started_ns) // 1000, (publisher.sent, publisher.dropped)))


if __name__ == "__main__":
    _serve(worker.parent_link())
