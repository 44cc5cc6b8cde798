"""The processing stage in a process of its own: :class:`ProcessWorker` offers the calls of
:class:`~mocapd.daemon.process.Processor` that the runtime makes, and a worker process (:mod:`.worker`) runs the
Processor itself and makes the frame set's messages.

Why: processing a frame set is a couple of milliseconds of Python and small numpy calls. In the daemon's process it
shares one interpreter lock with eight camera threads, the trigger's threads and the assembler, each waking hundreds
of times a second; on this 2-core machine at 100 Hz that left it a tenth of a core, 19 frame sets a second, while the
same work in a process of its own, on the same loaded machine, took 3.7 ms a set. Only frame sets (centroids) go to
the worker and only the messages, ready to send, come back: pixels never leave the camera threads, and the results
are never unpickled in the daemon (a Result costs 0.5 ms to unpickle, its two messages a few µs).

Each call sends its arguments and waits for the answer (the daemon's interpreter lock is free meanwhile); an error
raised by the stage comes back and is raised again; a worker that has gone is :class:`~mocapd.daemon.worker.WorkerLost`.
Frame sets cross the link packed (:func:`pack`, :func:`unpack`), each field of the centroids as one array over all
cameras: eight cameras' frame set is packed and pickled in 0.035 ms instead of 0.09 (eight Centroids of six arrays
each), and unpickled and unpacked in 0.035 ms instead of 0.06.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from . import worker
from .assemble import CameraSyncStats, FrameSet
from .calibration.calfile import Calibration
from .detect import Centroids
from .errors import MocapError
from .model.markerset import MarkerSet
from .model.subject import Subject
from .process import Processor, messages_of

NAME = "the processing worker"


class ProcessWorker:
    """A :class:`~mocapd.daemon.process.Processor` of ``calibration``, ``markerset``, ``subject`` and
    ``min_markers`` in a worker process. :attr:`subject`, :attr:`labelled` and :attr:`static_missing` mirror the
    worker's. :attr:`cpu_us` is the worker's CPU time spent on the calls so far (µs). :meth:`close` stops it."""

    def __init__(self, calibration: Calibration, markerset: MarkerSet, *, subject: Subject | None = None,
                 min_markers: int = 3):
        self._process, self._link = worker.spawn(__name__)
        try:
            self._link.send((calibration, markerset, subject, min_markers))
            worker.started(self._link, NAME)
        except BaseException:
            self.close()
            raise
        self.subject = subject
        self.labelled = False
        self.static_missing: tuple[str, ...] = ()
        """The markers the last static labelling did not find."""
        self.cpu_us = 0

    def messages(self, frame_set: FrameSet, counters: Mapping[str, CameraSyncStats], *, mode: str,
                 recording: bool) -> list[list[bytes]]:
        """Process ``frame_set``: its messages (:func:`~mocapd.daemon.process.messages_of`), ready to publish."""
        return self._call("messages", pack(frame_set), counters, mode, recording)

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
            ok, value, cpu_us = self._link.recv()
        except (EOFError, OSError) as e:
            raise worker.WorkerLost(f"{NAME} has gone ({e or type(e).__name__})") from e
        self.cpu_us += cpu_us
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


def _messages(processor: Processor, frame_set: tuple, counters: Mapping[str, CameraSyncStats], mode: str,
              recording: bool) -> list[list[bytes]]:
    return messages_of(processor.process(unpack(frame_set)), counters, mode=mode, recording=recording)


def _start(processor: Processor, frame_sets: Sequence[tuple], calibrate: bool, static: str
           ) -> tuple[Subject, tuple[str, ...]]:
    subject = processor.start([unpack(fs) for fs in frame_sets], calibrate=calibrate, static=static)
    return subject, tuple(processor.pipeline.static_labels.missing)


def _replace(processor: Processor, calibration: Calibration | None, subject: Subject | None) -> None:
    processor.replace(calibration=calibration, subject=subject)


REQUESTS = {"messages": _messages, "start": _start, "replace": _replace}


def _serve(link) -> None:
    """The worker: a Processor of what the first message gives, answering ``(request, args)`` with ``(ok, value,
    cpu_us)`` until told to stop (None) or the link closes."""
    calibration, markerset, subject, min_markers = link.recv()
    processor = worker.set_up(link, lambda: Processor(calibration, markerset, subject=subject,
                                                      min_markers=min_markers))
    while processor is not None:
        try:
            request = link.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        name, args = request
        started_ns = time.thread_time_ns()
        try:
            reply = (True, REQUESTS[name](processor, *args))
        except MocapError as e:
            reply = (False, e)
        except Exception as e:                      # the daemon counts it and goes on; it may not unpickle, so text
            reply = (False, RuntimeError(f"{type(e).__name__}: {e}"))
        link.send((*reply, (time.thread_time_ns() - started_ns) // 1000))


if __name__ == "__main__":
    _serve(worker.parent_link())
